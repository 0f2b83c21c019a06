"""``ppt.learn.bank``: the estimator's practice on a bank of simulated throws of known planes, and
the bank's transitions in the SAC batches."""

import functools

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from ppt.config import override, preset
from ppt.host import build_fleets
from ppt.learn import estimator, observation, relabel, sac, task, updates
from ppt.learn.bank import (
    PracticeBank,
    bank_histories,
    bank_transitions,
    estimator_practice,
    held_prefix,
    simulated_histories,
)
from ppt.learn.learner import make_train
from ppt.sim.throw import TRAJECTORY_FEATURES
from tests.learn.helpers import _plain_parameters, reads_run, tiny, trained

BANKED = ("identity=estimate", "estimator.histories=8", "estimator.throws=6", "estimator.updates=2")


@reads_run("onestep", *BANKED)
def test_each_training_step_practises_the_estimator_on_the_bank_and_sac_leaves_it_alone():
    """``estimator.updates`` practice steps in every training step, from the first one, whether
    SAC stepped or not; the SAC steps give the estimator none."""
    config, _, _ = tiny("onestep", *BANKED)
    state, metrics = trained("onestep", *BANKED)
    adam_steps = lambda s: int(optax.tree_utils.tree_get(s.estimator.opt_state, "count"))  # noqa: E731
    assert 0 < np.sum(np.isfinite(metrics["critic_loss"])) < config.steps  # SAC stepped, not from the first step
    assert adam_steps(state) == config.steps * config.estimator.updates
    assert np.all(np.isfinite(metrics["estimator_loss"]))
    after, m = jax.jit(functools.partial(updates.sac_updates, config=config))(state, jax.random.PRNGKey(1))
    assert adam_steps(after) == adam_steps(state) and set(m) == set(updates.SAC_METRICS)
    for a, b in zip(jax.tree.leaves(after.estimator), jax.tree.leaves(state.estimator)):
        np.testing.assert_array_equal(a, b)


def test_simulated_histories_are_the_throws_fly_makes():
    config, fleets, _ = tiny("onestep", *BANKED)
    design = jnp.array([0, 1, 1], jnp.int32)
    action = jax.random.uniform(jax.random.PRNGKey(0), (3, config.history, 3), minval=-1, maxval=1)
    rng = jax.random.PRNGKey(1)
    trajectory, mask = simulated_histories(fleets[0], design, action, rng, config)
    assert trajectory.shape[:2] == mask.shape[:2] == (3, config.history)
    l_rng, t_rng = jax.random.split(rng)
    launch = task.sample_launches(l_rng, 3 * config.history, config.task)
    target = task.sample_targets(t_rng, 3 * config.history, config.task)
    flight = relabel.fly(fleets[0], jnp.repeat(design, config.history), action.reshape(-1, 3), launch, target, config)
    np.testing.assert_array_equal(trajectory.reshape(flight.trajectory.shape), flight.trajectory)
    np.testing.assert_array_equal(mask.reshape(flight.mask.shape), flight.mask)
    assert not np.allclose(trajectory[1, 0], trajectory[1, 1])  # another launch, another flight


def test_held_prefix_holds_the_first_k_throws_for_every_k():
    held = np.asarray(held_prefix(jax.random.PRNGKey(0), 4000, 5))
    k = held.sum(axis=1)
    np.testing.assert_array_equal(held, np.arange(5)[None] < k[:, None])  # a prefix
    np.testing.assert_array_equal(np.unique(k), np.arange(6))  # from no history to a full one
    assert np.all(np.abs(np.bincount(k) / 4000 - 1 / 6) < 0.03)


@pytest.mark.smoke  # keeps make test within CI's time; make smoke runs it
def test_the_estimator_practises_on_planes_of_its_own_before_the_first_throw():
    """``estimator.pretrain`` practice steps in ``init``, deterministic in its key; with
    ``estimator.designs`` > 0 on a bank of planes drawn for the estimator alone
    (``ppt.host.practice_fleet``), which ``make_train`` insists on."""
    from ppt.host import practice_fleet, practice_source

    config = override(preset("tiny", "onestep"), [*BANKED, "estimator.pretrain=1", "estimator.designs=4"])
    fleets = tiny("onestep", *BANKED)[1]
    assert practice_fleet(config).num_designs == 4 != config.designs
    assert practice_fleet(override(config, ["identity=vae"])) is None
    own = practice_source(config, fleets[0])
    trained_planes = practice_source(override(config, ["estimator.designs=0"]), fleets[0])
    assert own.num_designs == 4 and trained_planes.num_designs == config.designs
    with pytest.raises(ValueError, match="got none"):
        make_train(config, fleets[0])
    with pytest.raises(ValueError, match="ask for a bank of 4 planes"):
        make_train(config, fleets[0], practice=trained_planes)
    with pytest.raises(ValueError, match="ask for none"):
        make_train(override(config, ["identity=vae"]), fleets[0], practice=own)
    count = lambda reader: int(optax.tree_utils.tree_get(reader.opt_state, "count"))  # noqa: E731
    trainer = make_train(config, fleets[0], practice=own)
    init = functools.partial(jax.jit(trainer.init), data=trainer.data)
    pretrained, again = init(jax.random.PRNGKey(0)).estimator, init(jax.random.PRNGKey(0)).estimator
    for a, b in zip(jax.tree.leaves(pretrained), jax.tree.leaves(again)):
        np.testing.assert_array_equal(a, b)
    unpractised = override(config, ["estimator.pretrain=0"])
    other = make_train(unpractised, fleets[0], practice=own)
    start = jax.jit(other.init)(jax.random.PRNGKey(0), other.data)
    assert count(pretrained) == 1 and count(start.estimator) == 0
    key = jax.random.fold_in(jax.random.PRNGKey(0), 2)
    practise = jax.jit(functools.partial(estimator_practice, updates=1, config=config))
    for bank, same in ((own, True), (trained_planes, False)):
        want, _ = practise(start.estimator, bank, key)
        close = np.concatenate([
            np.isclose(a, b, rtol=1e-4, atol=1e-6).ravel()
            for a, b in zip(jax.tree.leaves(pretrained.params), jax.tree.leaves(want.params))
        ])  # fmt: skip
        # Adam's first step is +-lr wherever the gradient is not nearly 0, so the two programs'
        # rounding flips the odd parameter whose gradient is (one in 10,000 on one CPU, none on another)
        assert (close.mean() > 0.999) == same, close.mean()


def test_bank_histories_are_throws_of_one_plane_without_repeats():
    P, K, T, n = 5, 4, 3, 3
    ids = np.arange(P * K, dtype=np.float32).reshape(P, K)  # throw (p, k) is the number p * K + k throughout
    bank = PracticeBank(
        trajectory=jnp.broadcast_to(jnp.asarray(ids)[:, :, None, None], (P, K, T, 2)),
        mask=jnp.ones((P, K, T), bool).at[:, :, -1].set(jnp.asarray(ids % 2 == 0)),
        action=jnp.broadcast_to(jnp.asarray(ids)[:, :, None], (P, K, 3)),
        target=jnp.arange(P, dtype=jnp.float32)[:, None] * jnp.ones((1, 2)),
    )
    picked = bank_histories(bank, jax.random.PRNGKey(0), 400, n)
    trajectory, mask, action, target = (
        np.asarray(x) for x in (picked.trajectory, picked.mask, picked.action, picked.target)
    )
    throws = trajectory[:, :, 0, 0].astype(int)  # (H, n)
    plane = throws // K
    assert np.all(plane == plane[:, :1]) and np.all(target == plane[:, :1])  # one plane, its target
    np.testing.assert_array_equal(action[..., 2], throws)  # each throw's own action
    assert all(len(set(h)) == n for h in throws)  # no throw twice
    np.testing.assert_array_equal(mask[:, :, -1], throws % 2 == 0)  # each throw's own mask
    assert len(set(plane[:, 0])) == P and len({tuple(h) for h in throws}) > 100  # many planes, many orders


def test_the_estimator_practises_on_a_bank_of_throws():
    """``practice_source`` simulates ``estimator.throws`` random throws of each training plane once,
    and every practice step, from ``init``'s on, draws its histories from that bank."""
    from ppt.host import practice_source

    config = override(preset("tiny", "onestep"), list(BANKED))
    fleets = tiny("onestep", *BANKED)[1]
    bank = practice_source(config, fleets[0])
    assert isinstance(bank, PracticeBank) and bank.trajectory.shape[:2] == (config.designs, 6)
    np.testing.assert_allclose(bank.target, _plain_parameters(fleets[0].vertices, config), rtol=1e-5)
    assert not np.allclose(bank.trajectory[0, 0], bank.trajectory[0, 1])  # six throws, not one six times
    with pytest.raises(ValueError, match="ask for a bank of"):
        make_train(config, fleets[0])
    with pytest.raises(ValueError, match="must be the estimator's bank"):
        make_train(config, fleets[0], practice=fleets[0])
    # the training step practises on it (the first test); here the bank in init
    pretrained = make_train(override(config, ["estimator.pretrain=2"]), fleets[0], practice=bank)
    state = jax.jit(pretrained.init)(jax.random.PRNGKey(0), pretrained.data)
    assert int(optax.tree_utils.tree_get(state.estimator.opt_state, "count")) == 2
    rng = jax.random.PRNGKey(4)
    new, loss = jax.jit(functools.partial(estimator_practice, updates=1, config=config))(state.estimator, bank, rng)
    d_rng, _, h_rng, _ = jax.random.split(jax.random.split(rng, 1)[0], 4)
    picked = bank_histories(bank, d_rng, config.estimator.histories, config.history)
    trajectory, mask, target = picked.trajectory, picked.mask, picked.target
    held = held_prefix(h_rng, config.estimator.histories, config.history)
    weight = jnp.ones(config.estimator.histories)
    want, m = estimator.update(state.estimator, trajectory, mask, held, target, weight)
    np.testing.assert_allclose(float(loss), float(m["loss"]), rtol=1e-4)
    for a, b in zip(jax.tree.leaves(new.params), jax.tree.leaves(want.params)):
        np.testing.assert_allclose(a, b, rtol=1e-4, atol=1e-6)


BANK_SHARE = (*BANKED, "critic=miss", "action_frame=target", "bank_share=0.25")


@pytest.mark.parametrize("frame, critic", [("target", "miss"), ("world", "reward")])
def test_bank_transitions_score_what_their_launch_flies_on_their_plane(frame, critic):
    """``bank_transitions``: a banked throw turned to a uniform yaw and aimed at a new target is
    scored as that launch, flown from that height at that target, really scores (to the record
    interval's chord); its pitch and speed are the bank's, its state a history of 0 to n throws.
    In the world frame the yaw is the world's and the state says the target's bearing; with the
    critic of Q there is no outcome to regress."""
    from ppt.host import bank_of_throws

    config = override(
        preset("tiny", "onestep"),
        [*BANK_SHARE, f"action_frame={frame}", f"critic={critic}", "flight.max_time=3.0", "flight.record_points=64"],
    )
    plane = build_fleets(config)[0].take(jnp.array([0]))  # one plane: every transition is of it
    bank = bank_of_throws(plane, config.estimator.throws, jax.random.PRNGKey(1), config)
    reader = estimator.init(jax.random.PRNGKey(2), bank.trajectory[0], bank.mask[0], bank.target.shape[-1])
    N = 64
    batch = jax.jit(functools.partial(bank_transitions, count=N, config=config))(bank, reader, jax.random.PRNGKey(3))
    obs, action = np.asarray(batch.obs), np.asarray(batch.action)
    h, d, direction = obs[:, 0], obs[:, 2], obs[:, 3:6]  # L1-normalized: rescaled to the distance
    launch = np.stack([0 * h, 0 * h, h], -1)
    target = launch + direction * (d / np.linalg.norm(direction, axis=-1))[:, None]
    np.testing.assert_allclose(target[:, 2], obs[:, 1], atol=1e-4)
    flight = relabel.fly(plane, jnp.zeros(N, jnp.int32), batch.action, launch, target, config)
    np.testing.assert_allclose(
        -np.asarray(batch.reward), -np.asarray(task.reward(flight, task.task_features(launch, target))), atol=0.03
    )
    if frame == "world":
        assert np.ptp(np.arctan2(target[:, 0], target[:, 1])) > 0.5  # the world's bearings, not one
    if critic == "reward":
        assert batch.outcome is None
    else:
        miss = task.miss_vectors(flight.trajectory[..., :3], flight.mask, launch, target, config.action_frame)
        np.testing.assert_allclose(batch.outcome, miss, atol=0.03)
    assert np.ptp(-np.asarray(batch.reward)) > 1.0  # targets of the task's distribution, not one
    stored = {tuple(a) for a in np.asarray(bank.action[0][:, ::2]).round(5)}
    assert all(tuple(a) in stored for a in action[:, ::2].round(5))
    assert action[:, 1].min() < -0.5 and action[:, 1].max() > 0.5  # the yaw across the bounds
    held = np.unique((obs[:, -1] * config.history).round(3))
    np.testing.assert_array_equal(held, np.arange(config.history + 1))  # every history length
    assert np.all(np.asarray(batch.done)) and np.all(np.asarray(batch.weight) == 1)


def test_a_bank_transitions_history_is_other_throws_of_its_plane(monkeypatch):
    """The throw a banked transition scores and the throws its state reads are of one plane, the
    scored one not among them, none twice: each throw's number rides in its height, which the turn
    to a new heading leaves alone."""
    P, K, T = 5, 8, 4
    config = override(preset("tiny", "onestep"), [*BANK_SHARE, "history=3", "estimator.throws=8"])
    ids = np.arange(P * K, dtype=np.float32).reshape(P, K)
    trajectory = np.zeros((P, K, T, TRAJECTORY_FEATURES), np.float32)
    trajectory[..., 2], trajectory[..., 4] = ids[:, :, None], 1.0  # height: the throw's number; flying along +y
    bank = PracticeBank(jnp.asarray(trajectory), jnp.ones((P, K, T), bool), jnp.zeros((P, K, 3)), jnp.zeros((P, 2)))
    reader = estimator.init(jax.random.PRNGKey(0), bank.trajectory[0], bank.mask[0], 2)
    seen = {}
    real_state, real_distance = observation.estimated_state, task.path_distance
    monkeypatch.setattr(
        observation,
        "estimated_state",
        lambda r, f, tr, *a: seen.setdefault("history", tr) is None or real_state(r, f, tr, *a),
    )
    monkeypatch.setattr(
        task, "path_distance", lambda pts, *a: seen.setdefault("scored", pts) is None or real_distance(pts, *a)
    )
    bank_transitions(bank, reader, jax.random.PRNGKey(1), 200, config)
    history = np.asarray(seen["history"])[:, :, 0, 2].astype(int)  # (N, n)
    scored = np.asarray(seen["scored"])[:, 0, 2].astype(int)  # (N,)
    assert history.shape == (200, config.history)
    assert np.all(history // K == (scored // K)[:, None])  # one plane
    assert not np.any(history == scored[:, None]) and all(len(set(h)) == config.history for h in history)
    assert len(set(scored // K)) == P


def test_bank_share_makes_that_share_of_every_sac_batch_from_the_bank(monkeypatch):
    """With ``bank_share`` each SAC step's batch is ``bank_rows`` bank transitions after the rest
    of the replay's; the run trains."""
    from ppt.host import practice_source

    config = override(preset("tiny", "onestep"), list(BANK_SHARE))
    fleets = build_fleets(config)
    bank = practice_source(config, fleets[0])
    seen = []
    real_update, real_bank = sac.update, bank_transitions
    monkeypatch.setattr(sac, "update", lambda state, batch, *a: seen.append(batch) or real_update(state, batch, *a))
    monkeypatch.setattr("ppt.learn.bank.bank_transitions", lambda *a: seen.append(a[3]) or real_bank(*a))
    trainer = make_train(config, fleets[0], practice=bank)
    state, metrics = jax.jit(trainer.chunk)(jax.jit(trainer.init)(jax.random.PRNGKey(0), trainer.data), trainer.data)
    count, batch = seen[0], seen[1]
    assert count == updates.bank_rows(config) == 2 and batch.obs.shape[0] == config.sac.batch_size
    assert np.all(np.isfinite(np.asarray(metrics["critic_loss"])[-1]))
    assert int(optax.tree_utils.tree_get(state.sac.critic_opt, "count")) == config.gradient_steps
    with pytest.raises(ValueError, match="pass it as practice"):
        updates.sac_updates(state, jax.random.PRNGKey(0), config)
