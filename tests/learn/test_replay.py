import jax
import jax.numpy as jnp
import numpy as np

from ppt.learn import replay as rb


def _add(r, ids_from, count, history):
    b = count
    traj = jnp.broadcast_to(jnp.arange(ids_from, ids_from + b, dtype=jnp.float32)[:, None, None], (b, 4, 10))
    return rb.add(
        r, jnp.zeros((b, 6)), jnp.zeros((b, 6)), jnp.zeros((b, 3)), jnp.arange(b, dtype=jnp.float32),
        jnp.zeros(b, bool), history, traj, jnp.ones((b, 4), bool),
    )  # fmt: skip


def test_trajectories_are_found_by_id_until_overwritten():
    r = rb.init(capacity=6, history=2, action_dim=3, points=4, features=10)
    r, ids = _add(r, 0, 4, jnp.full((4, 2), rb.MISSING, jnp.int32))
    np.testing.assert_array_equal(ids, [0, 1, 2, 3])
    r, ids = _add(r, 4, 4, jnp.array([[0, 1], [2, 3], [-1, 5], [6, 7]], jnp.int32))
    np.testing.assert_array_equal(ids, [4, 5, 6, 7])
    traj, mask, available = rb.lookup(r, jnp.array([0, 1, 2, 5, 7, -1, 8]))
    # ids 0 and 1 were overwritten by 6 and 7; 8 was never added; -1 is an empty slot.
    np.testing.assert_array_equal(available, [False, False, True, True, True, False, False])
    assert not mask[0].any() and mask[2].all()
    np.testing.assert_array_equal(traj[2:5, 0, 0], [2.0, 5.0, 7.0])


def test_sampling_covers_exactly_the_held_throws():
    r = rb.init(capacity=5, history=0, action_dim=3, points=4, features=10)
    r, _ = _add(r, 0, 3, jnp.zeros((3, 0), jnp.int32))
    ids = np.asarray(rb.sample(r, jax.random.PRNGKey(0), 1000))
    assert set(ids) == {0, 1, 2}
    for start in (3, 6):
        r, _ = _add(r, start, 3, jnp.zeros((3, 0), jnp.int32))
    ids = np.asarray(rb.sample(r, jax.random.PRNGKey(1), 2000))
    assert set(ids) == {4, 5, 6, 7, 8}


def test_shift_in_drops_the_oldest_and_appends_the_newest():
    h = jnp.array([[-1, -1, 3], [1, 2, 3]])
    np.testing.assert_array_equal(rb.shift_in(h, jnp.array([7, 8])), [[-1, 3, 7], [2, 3, 8]])
    assert rb.shift_in(jnp.zeros((2, 0), jnp.int32), jnp.array([1, 2])).shape == (2, 0)


def test_the_first_throw_is_found_and_missing_is_never_a_throw():
    r = rb.init(capacity=4, history=2, action_dim=3, points=4, features=10)
    assert rb.MISSING < 0  # ids count from 0: an empty slot must never name a throw
    r, ids = _add(r, 0, 2, jnp.full((2, 2), rb.MISSING, jnp.int32))
    traj, mask, available = rb.lookup(r, jnp.array([0, 1, rb.MISSING]))
    np.testing.assert_array_equal(available, [True, True, False])
    assert mask[0].all() and not mask[2].any() and float(traj[0, 0, 0]) == 0.0
    np.testing.assert_array_equal(r.history[:2], np.full((2, 2), rb.MISSING))
