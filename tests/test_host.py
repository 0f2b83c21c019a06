"""ppt.host: the unseen planes alone, and the best-launch cache (runs that evaluate on the same episodes share one search)."""

import concurrent.futures
import dataclasses
import threading
import types

import jax
import numpy as np
import pytest

from ppt import host
from ppt.config import override, preset
from ppt.oracle import SearchConfig

SEARCH = SearchConfig(grid=(2, 3, 2), population=4, elites=2, iterations=1)


@pytest.fixture(scope="module")
def setup():
    config = preset("tiny", "onestep")
    return config, host.build_fleets(config)[1]


@pytest.fixture
def counted(monkeypatch):
    """The number of searches actually run."""
    calls = []
    search = host.evaluation_best_launch

    def counting(*args, **kwargs):
        calls.append(1)
        return search(*args, **kwargs)

    monkeypatch.setattr(host, "evaluation_best_launch", counting)
    return calls


def test_the_cache_returns_the_search_it_stored_and_searches_once(setup, counted, tmp_path):
    config, fleet = setup
    rng = host.run_keys(config).evaluation
    fresh = host.best_launch_misses(config, fleet, rng, SEARCH)
    first = host.best_launch_misses(config, fleet, rng, SEARCH, cache=tmp_path)
    again = host.best_launch_misses(config, fleet, rng, SEARCH, cache=tmp_path)
    assert len(counted) == 2  # the uncached call and the first cached one
    np.testing.assert_array_equal(first, fresh)
    np.testing.assert_array_equal(again, fresh)
    assert again.shape == (config.evaluation.episodes, config.history + 1)
    (entry,) = tmp_path.glob("*.npy")  # one entry, and no partial write left behind
    assert {p.name for p in tmp_path.iterdir()} == {entry.name, entry.with_suffix(".lock").name}


def test_training_choices_share_a_key_and_what_the_search_reads_does_not(setup):
    config, fleet = setup
    rng = host.run_keys(config).evaluation
    key = host.best_launch_key(config, fleet, rng, SEARCH)
    trained_otherwise = override(config, ["gradient_steps=7", "relabel=0.5", "seed=3", "sac.learning_rate=0.01"])
    assert host.best_launch_key(trained_otherwise, fleet, rng, SEARCH) == key
    other_targets = host.run_keys(override(config, ["evaluation.seed=9"])).evaluation
    assert host.best_launch_key(config, fleet, other_targets, SEARCH) != key
    assert host.best_launch_key(config, fleet, rng, dataclasses.replace(SEARCH, iterations=2)) != key
    assert host.best_launch_key(override(config, ["flight.max_time=0.9"]), fleet, rng, SEARCH) != key
    assert host.best_launch_key(override(config, ["evaluation.episodes=6"]), fleet, rng, SEARCH) != key
    other_planes = host.build_fleets(override(config, ["evaluation.seed=9"]))[1]
    assert host.best_launch_key(config, other_planes, rng, SEARCH) != key


def test_another_kind_of_device_does_not_read_this_ones_search(setup, monkeypatch):
    config, fleet = setup
    rng = host.run_keys(config).evaluation
    key = host.best_launch_key(config, fleet, rng, SEARCH)
    monkeypatch.setattr(host.jax, "devices", lambda: [types.SimpleNamespace(device_kind="NVIDIA H200")])
    assert host.best_launch_key(config, fleet, rng, SEARCH) != key


def test_the_unseen_planes_alone_are_the_second_of_both_fleets(setup):
    config, fleet = setup  # build_fleets(config)[1]
    np.testing.assert_array_equal(np.asarray(host.unseen_fleet(config).vertices), np.asarray(fleet.vertices))
    other = host.unseen_fleet(override(config, ["evaluation.seed=9"]))
    assert not np.array_equal(np.asarray(other.vertices), np.asarray(fleet.vertices))


BANKED = ("identity=vae+estimate", "history=2", "estimator.designs=3", "estimator.throws=4", "estimator.histories=4")


@pytest.fixture(scope="module")
def banked():
    config = override(preset("tiny", "onestep"), list(BANKED))
    return config, host.build_fleets(config)[0]


def test_the_bank_is_simulated_beside_work_that_sees_its_shapes_alone(banked):
    """``practice_beside`` hands ``work`` the bank's shapes (``practice_shapes``), nothing flown, and
    returns the bank that ``practice_source`` simulates, array for array."""
    config, fleet = banked
    seen = []

    def work(shapes):
        seen.append(shapes)
        return "compiled"

    bank, done = host.practice_beside(config, fleet, work)
    alone = host.practice_source(config, fleet)
    assert done == "compiled" and len(seen) == 1
    assert all(isinstance(leaf, jax.ShapeDtypeStruct) for leaf in jax.tree.leaves(seen[0]))
    for like, got, want in zip(jax.tree.leaves(seen[0]), jax.tree.leaves(bank), jax.tree.leaves(alone), strict=True):
        assert (like.shape, like.dtype) == (got.shape, got.dtype)
        np.testing.assert_array_equal(got, want)
    assert bank.num_designs == 3 and bank.trajectory.shape[1] == 4
    assert host.practice_beside(override(config, ["identity=vae"]), fleet, lambda shapes: shapes) == (None, None)


def test_a_failure_beside_the_bank_stops_it_and_is_raised(banked, monkeypatch):
    """An error (or a Ctrl-C) in the work beside the bank reaches the caller, and the bank is told to
    stop, which it does between two of its calls."""
    config, fleet = banked
    told = []

    def bank_of_throws(*args, stop=None, **kwargs):
        told.append(stop.wait(30))  # True once told, well before 30 s
        raise concurrent.futures.CancelledError

    def work(shapes):
        raise KeyboardInterrupt

    monkeypatch.setattr(host, "bank_of_throws", bank_of_throws)
    with pytest.raises(KeyboardInterrupt):
        host.practice_beside(config, fleet, work)
    assert told == [True]


def test_a_stopped_bank_flies_nothing_more(banked):
    config, fleet = banked
    stop = threading.Event()
    stop.set()
    with pytest.raises(concurrent.futures.CancelledError):
        host.bank_of_throws(fleet, 2, jax.random.PRNGKey(0), config, stop=stop)


class _Waiting:
    """A stand-in for a lowered program whose compile returns only once ``parties`` compiles are
    under way at the same time (or raises ``failure``)."""

    def __init__(self, barrier: threading.Barrier, name: str, failure: Exception | None = None):
        self.barrier, self.name, self.failure = barrier, name, failure

    def compile(self):
        if self.failure is not None:
            raise self.failure
        self.barrier.wait(timeout=10)  # a BrokenBarrierError where the compiles run one after another
        return self.name


def test_compile_together_compiles_side_by_side_and_keeps_the_names():
    barrier = threading.Barrier(3)
    programs = host.compile_together({n: _Waiting(barrier, n) for n in ("chunk", "init", "unseen")}, threads=3)
    assert programs == {"chunk": "chunk", "init": "init", "unseen": "unseen"}


def test_programs_compile_side_by_side_beside_an_accelerator_and_one_by_one_on_the_cpu():
    assert host.compile_threads(3, "gpu") == 3 and host.compile_threads(3, "tpu") == 3
    assert host.compile_threads(3, "cpu") == 1 and host.compile_threads(0, "gpu") == 1
    assert host.compile_threads(3) == 1  # the tests' backend


def test_compile_together_raises_a_failed_compile():
    barrier = threading.Barrier(1)
    with pytest.raises(ValueError, match="no such kernel"):
        host.compile_together(
            {"chunk": _Waiting(barrier, "chunk"), "init": _Waiting(barrier, "init", ValueError("no such kernel"))}
        )


def test_compile_together_gives_the_programs_jit_gives():
    f = jax.jit(lambda x: x * 2 + 1)
    g = jax.jit(lambda x: x.sum())
    x = np.arange(6.0, dtype=np.float32)
    programs = host.compile_together({"f": f.lower(x), "g": g.lower(x)})
    np.testing.assert_array_equal(programs["f"](x), f(x))
    np.testing.assert_array_equal(programs["g"](x), g(x))


def test_first_of_shapes_shares_one_program_between_fleets_of_the_same_shapes(setup):
    _, fleet = setup
    two, three = fleet.take(np.array([0, 1])), fleet.take(np.array([0, 1, 1]))
    sharing = host.first_of_shapes({"a": two, "b": three, "c": fleet.take(np.array([1, 0]))})
    assert sharing == {"a": "a", "b": "b", "c": "a"}


def test_eval_rows_count_throws_and_tell_the_splits_apart():
    """eval.csv's rows: the throws so far are the step times the environments, the training planes'
    split 0 and the unseen planes' 1, one row per throw number with its mean and spread."""
    rewards = {"train": np.array([[-1.0, -0.5], [-3.0, -1.5]]), "unseen": np.array([[-2.0, -1.0]])}
    rows = host.eval_rows(rewards, step=7, envs=64)
    assert [(r["split"], r["throw_number"]) for r in rows] == [(0, 1), (0, 2), (1, 1), (1, 2)]
    assert all(r["step"] == 7 and r["throws"] == 448 for r in rows)
    assert [float(r["mean"]) for r in rows] == [-2.0, -1.0, -2.0, -1.0] and float(rows[0]["std"]) == 1.0
