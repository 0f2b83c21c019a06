"""ppt.host: the unseen planes alone, and the best-launch cache (runs that evaluate on the same episodes share one search)."""

import dataclasses
import types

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
