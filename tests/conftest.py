"""CPU-only test settings: ppt's persistent compilation cache (every entry point's one), so each
program compiles once; XLA's CPU backend at optimization level 0 and with its older loop emitters in place of the fusion
emitters, because the tests' programs are tiny and compiling them is most of the suite's time
(level 0: a quarter less on the learner's and the throw's tests; the older emitters then another
two fifths of the whole suite, cold cache, 2 cores: docs/testing.md); every check passes either
way, their tolerances cover the rounding. absl (orbax's logger) at errors only, so a passing run
prints only pytest's own lines. Processes the tests start inherit the flags through the environment."""

import gc
import os
import sys
from pathlib import Path

os.environ.setdefault("JAX_PLATFORMS", "cpu")
TEST_XLA_FLAGS = {"xla_backend_optimization_level": "0", "xla_cpu_use_fusion_emitters": "false"}
for _flag, _value in TEST_XLA_FLAGS.items():  # a flag the environment sets wins
    if _flag not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} --{_flag}={_value}".strip()

import jax  # noqa: E402
import pytest  # noqa: E402
from absl import logging  # noqa: E402

import ppt  # noqa: E402, F401  (the one compilation cache of every entry point: ppt/__init__.py)

if jax.config.jax_compilation_cache_dir:  # the processes the tests start use it too
    os.environ["JAX_COMPILATION_CACHE_DIR"] = str(jax.config.jax_compilation_cache_dir)
jax.config.update("jax_persistent_cache_min_compile_time_secs", 0.5)
logging.set_verbosity(logging.ERROR)


@pytest.fixture(scope="session")
def tiny_sweep(tmp_path_factory):
    """One tiny multistep sweep (4 seeds, 12 steps) on this process's one device, trained in-process
    (experiments/sweep.py's main): the reference of tests/test_sweep.py's sharded run and the input of
    tests/test_experiments.py's sweep and paper-figure checks. Tests that use it share an xdist group,
    so the workers train it once between them."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import sweep

    out = tmp_path_factory.mktemp("tiny_sweep") / "sweep"
    args = ["--preset", "tiny", "--seeds", "0", "1", "2", "3", "episodes=8", "--devices", "1", "--no-progress"]
    assert sweep.main([*args, "--out", str(out)]) == 0
    return out


@pytest.fixture
def fake_record():
    """A builder of records (experiments/record.py's ``record``) from made-up misses, no training:
    on set e every episode and throw misses e + ``shift`` metres (``shift`` one value or one per
    seed), each of ``changes``' evaluations half that, the best launch e / 10, the training planes
    ``train``; ``about`` replaces the config, versions, device or search."""
    sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "experiments"))
    import numpy as np
    import record

    def build(eval_seeds, shift=0.0, seeds=(0, 1, 2), throws=6, changes=None, train=0.5, **about):
        changes = {} if changes is None else changes
        offsets = np.broadcast_to(np.asarray(shift, float).reshape(-1, 1, 1), (len(seeds), 2, throws))
        sets = {}
        for e in eval_seeds:
            miss = e + offsets
            others = {name: record.Scored(miss / 2) for name in changes}
            sets[e] = record.SetScores(record.Scored(miss), others, np.full((2, throws), e / 10))
        run = {"search": "medium", "config": {"setting": "onestep", "history": 5}, "versions": {"commit": "abc"},
               "device": {"platform": "gpu", "kind": "H100", "devices": ["cuda:0"]}, **about}  # fmt: skip
        trained = record.Scored(np.full((len(seeds), 2, throws), train))
        return record.record(list(seeds), sets, trained, changes=changes, train_seconds=1.0, seconds=2.0, **run)

    return build


def pytest_sessionfinish(session):
    """An xdist worker's last garbage collection, before it reports that it is done. Once it has,
    the controller closes its channel, and execnet sends a worker still busy 5 s later a SIGINT:
    pytest's own final collection (at unconfigure) could take that long on a worker's heap of
    compiled programs, and the KeyboardInterrupt then surfaced in JAX's garbage-collection callback
    as a PytestUnraisableExceptionWarning after a passing run. Here the collection runs within the
    session (xdist's report wraps this hook), so the one at unconfigure finds nothing left to do."""
    if hasattr(session.config, "workerinput"):
        gc.collect()
