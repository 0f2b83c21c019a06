"""``ppt.learn.relabel``: stored throws aimed at new targets score what their flights score against
them, stored states tell their targets, and the target frame turns the yaw with the bearing."""

import dataclasses
import functools

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from ppt.config import override
from ppt.learn import relabel, task, updates
from ppt.learn import replay as rb
from ppt.sim.throw import ActionBounds, launch_from_action
from tests.learn.helpers import EPISODE_HISTORIES, POINTS, _config, _replay, _vae, reads_run, tiny, trained


def _launch_and_target(features):
    """The launch (0, 0, h) and target that task features (N, 6) were computed from."""
    launch = np.stack([np.zeros(len(features)), np.zeros(len(features)), features[:, 0]], axis=-1)
    direction = features[:, 3:6]
    return launch, launch + direction * (features[:, 2] / np.linalg.norm(direction, axis=-1))[:, None]


def _relabel_replay(count=64, extra=2):
    """Straight flights from (0, 0, 3), stored with task features of targets of their own and
    ``extra`` numbers more per state (the privileged identity's design parameters)."""
    rng = np.random.default_rng(1)
    launch = np.stack([np.zeros(count), np.zeros(count), rng.uniform(1.0, 5.0, count)], axis=-1)
    ends = np.stack([rng.uniform(-4, 4, count), rng.uniform(3, 11, count), np.zeros(count)], axis=-1)
    t = np.linspace(0, 1, POINTS)[None, :, None]
    trajectory = np.zeros((count, POINTS, 10), np.float32)
    trajectory[..., :3] = launch[:, None] + t * (ends - launch)[:, None]
    trajectory[..., 3:6] = (ends - launch)[:, None]  # the straight flight's velocity, in a second
    target = np.asarray(task.sample_targets(jax.random.PRNGKey(5), count, task.TaskConfig()))
    features = np.concatenate([task.task_features(launch, target), rng.normal(size=(count, extra))], axis=-1)
    r = rb.init(count, 2, 3, POINTS, 10, 6 + extra)
    r = rb.add(
        r, jnp.asarray(features, jnp.float32), jnp.zeros((count, 6 + extra)), jnp.zeros((count, 3)),
        -jnp.arange(count, dtype=jnp.float32), jnp.zeros(count, bool), jnp.full((count, 2), -1, jnp.int32),
        jnp.asarray(trajectory), jnp.ones((count, POINTS), bool),
    )[0]  # fmt: skip
    return r, ends


def test_relabelled_transitions_score_their_flights_against_new_targets():
    r, ends = _relabel_replay()
    slots = jnp.arange(64)
    config = _config("onestep", relabel=1.0)
    features, _, reward, _ = map(np.asarray, relabel.relabel(r, slots, jax.random.PRNGKey(0), config))
    stored = np.asarray(r.task)
    np.testing.assert_array_equal(features[:, 6:], stored[:, 6:])  # what else a state holds is kept
    np.testing.assert_array_equal(features[:, 0], stored[:, 0])  # the launch height is the throw's own
    launch, target = _launch_and_target(features)
    old_launch, old_target = _launch_and_target(stored)
    np.testing.assert_allclose(launch, old_launch)
    assert np.all(np.linalg.norm(target - old_target, axis=-1) > 1e-3)  # every target is new
    radius, angle = np.hypot(target[:, 0], target[:, 1]), np.degrees(np.arctan2(-target[:, 0], target[:, 1]))
    lo, hi = config.task.radius
    assert np.all((radius > lo - 1e-4) & (radius < hi + 1e-4)) and np.all(np.abs(angle) < 30.01)
    # the reward is the miss of the straight flight from the launch to its end, by plain geometry
    along = np.clip(np.sum((target - launch) * (ends - launch), -1) / np.sum((ends - launch) ** 2, -1), 0, 1)
    miss = np.linalg.norm(launch + along[:, None] * (ends - launch) - target, axis=-1)
    np.testing.assert_allclose(reward, -miss, rtol=1e-4, atol=1e-4)


def test_a_relabel_fraction_replaces_that_share_and_leaves_the_rest_as_stored():
    r, _ = _relabel_replay(count=512)
    slots = jnp.arange(512)
    stored_features, stored_reward = np.asarray(r.task), np.asarray(r.reward)
    for fraction in (0.0, 0.3):
        config = _config("onestep", relabel=fraction)
        features, _, reward, _ = map(np.asarray, relabel.relabel(r, slots, jax.random.PRNGKey(2), config))
        kept = np.all(features == stored_features, axis=-1)
        np.testing.assert_array_equal(reward[kept], stored_reward[kept])
        assert np.all(reward[~kept] != stored_reward[~kept])
        assert abs((~kept).mean() - fraction) < 0.07


@pytest.mark.parametrize("setting", ["onestep", "multistep"])
def test_relabelling_changes_a_states_target_and_reward_and_nothing_else(setting):
    """The history's latents, the action, the weights and (multistep) the next state are the stored
    ones: a throw's flight, and so everything after it, does not depend on its target. (A one-step
    transition is terminal: its next state is its state, never bootstrapped.)"""
    config = _config(setting, relabel=1.0)
    r, v = _replay(16, EPISODE_HISTORIES), _vae(config)
    ids = jnp.array([0, 1, 2, 4, 5], jnp.int32)
    stored = updates.sac_batch(v, r, ids, config)
    relabelled = updates.sac_batch(v, r, ids, config, rng=jax.random.PRNGKey(3))
    np.testing.assert_array_equal(relabelled.obs[:, task.TASK_FEATURES :], stored.obs[:, task.TASK_FEATURES :])
    for name in ("action", "done", "weight", *(("next_obs",) if setting == "multistep" else ())):
        np.testing.assert_array_equal(getattr(relabelled, name), getattr(stored, name))
    assert np.all(np.asarray(relabelled.obs[:, 1:6] != stored.obs[:, 1:6]).any(axis=-1))
    np.testing.assert_array_equal(relabelled.obs[:, 0], stored.obs[:, 0])
    assert np.all(np.asarray(relabelled.reward != stored.reward))


@reads_run("onestep")
def test_relabelling_reaches_the_sac_updates():
    config, _, _ = tiny("onestep")
    state, _ = trained("onestep")
    agents = {}
    for fraction in (0.0, 1.0):
        c = override(config, [f"relabel={fraction}"])
        after, _ = jax.jit(functools.partial(updates.sac_updates, config=c))(state, jax.random.PRNGKey(1))
        agents[fraction] = after.sac
    critic = lambda a: jax.tree.leaves(a.critic)[0]  # noqa: E731
    assert not np.array_equal(critic(agents[0.0]), critic(agents[1.0]))


@reads_run("onestep")
def test_the_recorded_path_of_each_stored_throw_gives_back_its_reward():
    """What relabelling scores a throw by, the path through its recorded points, misses each
    training throw's own target by what the simulator measured at every physics step, to within a
    centimetre or two."""
    config, _, _ = tiny("onestep")
    state, _ = trained("onestep")
    r = state.replay
    held = min(int(r.count), r.capacity)
    _, target = _launch_and_target(np.asarray(r.task[:held, :6]))
    miss = task.path_distance(r.trajectory[:held, :, :3], r.mask[:held], jnp.asarray(target, jnp.float32))
    np.testing.assert_allclose(np.asarray(miss), -np.asarray(r.reward[:held]), rtol=0, atol=0.025)


@functools.cache
def _turned_throws():
    """Tiny planes thrown in the target frame at targets (6, 3), and the same throws at the
    targets turned 40 degrees about the vertical (``rotate``)."""
    config, fleets, _ = tiny("onestep", "action_frame=target")
    count = 6
    design = jnp.arange(count) % fleets[0].num_designs
    action = jax.random.uniform(jax.random.PRNGKey(0), (count, 3), minval=-0.8, maxval=0.8)
    launch = task.sample_launches(jax.random.PRNGKey(1), count, config.task)
    target = task.sample_targets(jax.random.PRNGKey(2), count, config.task)
    turn = np.radians(40.0)
    rotate = np.array([[np.cos(turn), -np.sin(turn), 0], [np.sin(turn), np.cos(turn), 0], [0, 0, 1]], np.float32)
    fly = jax.jit(functools.partial(relabel.fly, config=config))  # one program (test_residual.py's too), not op by op
    one = fly(fleets[0], design, action, launch, target)
    other = fly(fleets[0], design, action, launch, target @ rotate.T)
    return config, action, launch, target, rotate, one, other


@reads_run("onestep", "action_frame=target")
def test_in_the_target_frame_a_throw_flies_the_world_throw_turned_by_the_bearing():
    config, action, launch, target, rotate, one, other = _turned_throws()
    world = dataclasses.replace(config, action_frame="world")
    framed = relabel.launch_of(action, launch, target, config)
    turned = task.scale_action(action, config.task.bounds).at[:, 1].add(task.bearing(launch, target))
    as_world = launch_from_action(turned, launch, ActionBounds(yaw=(-180.0, 180.0)))  # past the bounds' 45
    np.testing.assert_allclose(framed.velocity, as_world.velocity, atol=1e-5)
    np.testing.assert_allclose(framed.quat, as_world.quat, atol=1e-6)
    # the same throw at the same target turned about the vertical: the same miss, the path turned
    np.testing.assert_allclose(other.min_distance, one.min_distance, atol=2e-3)
    np.testing.assert_allclose(other.landing_position, one.landing_position @ rotate.T, atol=1e-2)
    yaw = relabel.frame_yaw(one.trajectory, launch, target, config)  # the launch reads back as its action
    np.testing.assert_allclose(yaw, action[:, 1], atol=1e-4)
    assert np.abs(np.asarray(relabel.frame_yaw(one.trajectory, launch, target, world)) - action[:, 1]).max() > 0.05


@reads_run("onestep", "action_frame=target")
def test_a_stored_throw_tells_its_target_and_its_miss_vector_in_the_action_frame():
    config, action, launch, target, rotate, one, other = _turned_throws()
    world = dataclasses.replace(config, action_frame="world")
    for frame in (config, world):  # the target read back from what the replay stores
        features = task.task_features(launch, target, frame.action_frame)
        np.testing.assert_allclose(relabel.stored_targets(features, action, one.trajectory, frame), target, atol=1e-4)
    framed = task.task_features(launch, target, "target")  # read as the world's, they lose the bearing
    assert np.abs(np.asarray(relabel.stored_targets(framed, action, one.trajectory, world)) - target).max() > 0.1
    miss = np.asarray(task.miss_vectors(one.trajectory[..., :3], one.mask, launch, target, config.action_frame))
    np.testing.assert_allclose(
        np.linalg.norm(miss, axis=-1), task.path_distance(one.trajectory[..., :3], one.mask, target), rtol=1e-5
    )
    turned = task.miss_vectors(other.trajectory[..., :3], other.mask, launch, target @ rotate.T, config.action_frame)
    np.testing.assert_allclose(turned, miss, atol=5e-3)  # in the target frame a turned throw misses alike
    in_world = task.miss_vectors(one.trajectory[..., :3], one.mask, launch, target, world.action_frame)
    other_world = task.miss_vectors(
        other.trajectory[..., :3], other.mask, launch, target @ rotate.T, world.action_frame
    )
    np.testing.assert_allclose(other_world, np.asarray(in_world) @ rotate.T, atol=5e-3)  # in the world, turned
    assert np.abs(np.asarray(in_world) - miss).max() > 0.05


def test_target_frame_relabelling_turns_the_yaw_with_the_new_target():
    r, ends = _relabel_replay(count=512)
    config = _config("onestep", relabel=1.0, action_frame="target")
    rng = jax.random.PRNGKey(3)
    features, action, reward, _ = map(np.asarray, relabel.relabel(r, jnp.arange(512), rng, config))
    launch, _ = _launch_and_target(features)
    target = np.asarray(task.sample_targets(jax.random.split(rng)[1], 512, config.task))
    kept = np.all(features == np.asarray(r.task), axis=-1)
    assert 0.02 < kept.mean() < 0.5  # some new targets lie too far round for any yaw in the bounds
    np.testing.assert_array_equal(action[kept], np.asarray(r.action)[kept])
    np.testing.assert_array_equal(action[:, [0, 2]], np.asarray(r.action)[:, [0, 2]])  # pitch and speed
    heading = np.degrees(np.arctan2(-(ends - launch)[:, 0], (ends - launch)[:, 1]))
    low, high = config.task.bounds.yaw
    flown = task.bearing(launch, target) + low + (action[:, 1] + 1) / 2 * (high - low)
    np.testing.assert_allclose(flown[~kept], heading[~kept], atol=1e-3)  # each launch as it flew
    assert np.all(np.abs(action[~kept, 1]) <= 1)
    np.testing.assert_allclose(features[~kept, :6], task.task_features(launch, target, "target")[~kept], rtol=1e-5)
    np.testing.assert_allclose(reward[~kept], -task.path_distance(r.trajectory[:, :, :3], r.mask, target)[~kept])
